"""A Python client of the GCS daemon over Zenoh (what ``columba mission`` uses).

    with GcsClient.connect("tcp/127.0.0.1:7447") as gcs:
        reply = gcs.upload("configs/paper_table2.toml", start=True)
        final = gcs.wait(reply.mission_id)
        print(final["result"])

Every call is a Zenoh query; a daemon that does not answer raises :class:`GcsUnreachable`.
The session is authenticated as the ``operator`` identity (:mod:`columba.gcs.security`;
``credentials``, else ``$COLUMBA_CREDENTIALS`` or ``columba-data/security/credentials.json``)
and a reply counts only if it carries the GCS's signature; ``insecure=True`` is the
logged lab-bench shortcut.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from columba.gcs.protocol import DEFAULT_PREFIX, CommandRequest, Keys, SwarmPlan, UploadReply
from columba.gcs.security import OPERATOR_USER, Credentials, Verifier, resolve_credentials
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT, ZenohSettings, open_session
from columba.planner.mission.schema import MissionError

TERMINAL_PHASES = frozenset({"completed", "failed", "aborted", "landing"})
#: Files larger than this are not even read: no daemon's [upload] max_bytes is meant to be this large.
MAX_UPLOAD_BYTES = 256 << 20


class GcsError(RuntimeError):
    """The daemon answered a query with an error (e.g. no plan yet)."""


class GcsUnreachable(GcsError):
    """No GCS daemon answered."""


class GcsClient:
    """Queries the daemon over one Zenoh session (opened here, or given)."""

    def __init__(self, session: Any, *, prefix: str = DEFAULT_PREFIX, owns_session: bool = False,
                 verifier: Verifier | None = None) -> None:
        self.session = session
        self.keys = Keys(prefix)
        self._owns_session = owns_session
        self._verifier = verifier  # None: replies are taken unsigned (insecure)

    @classmethod
    def connect(
        cls,
        endpoints: list[str] | str = DEFAULT_ENDPOINT,
        *,
        prefix: str = DEFAULT_PREFIX,
        config_file: Path | None = None,
        credentials: Credentials | str | Path | None = None,
        insecure: bool = False,
    ) -> "GcsClient":
        """A client session to the router(s) at ``endpoints`` (or per a Zenoh JSON5 file),
        as the operator; raises :class:`~columba.gcs.security.SecurityError` without
        credentials unless ``insecure``."""
        eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        settings = ZenohSettings(mode="client", listen=[], connect=eps, config_file=config_file)
        creds = credentials if isinstance(credentials, Credentials) else \
            resolve_credentials(credentials, insecure=insecure, who="client")
        verifier = None
        if creds is not None:
            if not insecure:
                settings = settings.with_auth(OPERATOR_USER, creds.password(OPERATOR_USER))
            verifier = Verifier(creds.gcs_public_key)
        try:
            session = open_session(settings)
        except Exception as err:
            raise GcsUnreachable(f"cannot reach a Zenoh router at {', '.join(eps) or config_file}: {err}") from None
        return cls(session, prefix=prefix, owns_session=True, verifier=verifier)

    def close(self) -> None:
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> "GcsClient":
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ queries
    def _query(self, key: str, *, payload: str | bytes | None = None, attachment: str | None = None,
               timeout_s: float = 10.0) -> bytes:
        kwargs: dict[str, Any] = {"timeout": timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
        if attachment is not None:
            kwargs["attachment"] = attachment
        errors: list[str] = []
        for reply in self.session.get(key, **kwargs):
            if reply.ok is not None:
                if self._verifier is not None and not self._verifier.check_sample(reply.ok):
                    errors.append("a reply without a valid GCS signature (ignored)")
                    continue
                return bytes(reply.ok.payload.to_bytes())
            errors.append(reply.err.payload.to_string())
        if errors:
            raise GcsError(f"{key}: {errors[0]}")
        raise GcsUnreachable(f"no GCS daemon answered {key} within {timeout_s:g} s")

    def upload(
        self,
        mission: str | Path,
        *,
        start: bool = False,
        source: str | None = None,
        timeout_s: float = 300.0,
    ) -> UploadReply:
        """Upload mission TOML text, or a file path (a ``Path``, or a one-line ``str`` naming a file).

        Returns the daemon's :class:`UploadReply` (``ok=False`` with ``error`` and
        ``field`` for an invalid mission).  An unreadable file raises :class:`MissionError`.
        """
        payload, name = self._mission_payload(mission)
        # The bytes go as they are: the daemon checks their size, encoding and counts
        # against its own [upload] limits and names the one a mission breaks.
        opts = {"start": start, "source": source or name}
        raw = self._query(self.keys.upload, payload=payload, attachment=json.dumps(opts), timeout_s=timeout_s)
        return UploadReply.model_validate_json(raw)

    def replan(
        self,
        *,
        obstacle: tuple[float, float, float] | None = None,
        goal: tuple[float, float] | None = None,
        mission: str | Path | None = None,
        mission_id: str | None = None,
        source: str | None = None,
        timeout_s: float = 60.0,
    ) -> UploadReply:
        """Change the current mission in flight: add a disc ``obstacle`` (x, y, r [m]),
        move the ``goal`` (x, y [m]), or give a new ``mission`` (TOML text or a file path)
        with the same id; exactly one of them.  ``mission_id``: only if it is the current
        one.  Returns the daemon's :class:`UploadReply`: ``ok`` with the new plan
        ``version`` and ``summary`` (``plan_time_s``, ``hold``, ...), or ``ok=False`` with
        ``error`` and ``field`` (``route``: the update left no route, the mission failed)."""
        given = [x is not None for x in (obstacle, goal, mission)]
        if sum(given) != 1:
            raise ValueError("give exactly one of obstacle, goal, mission")
        opts: dict[str, Any] = {"mission_id": mission_id, "source": source or "<replan>"}
        payload: str | bytes = b""
        if obstacle is not None:
            opts.update(replan="obstacle", obstacle=[float(v) for v in obstacle])
        elif goal is not None:
            opts.update(replan="goal", goal=[float(v) for v in goal])
        else:
            assert mission is not None
            payload, name = self._mission_payload(mission)
            opts.update(replan="mission", source=source or name)
        raw = self._query(self.keys.upload, payload=payload, attachment=json.dumps(opts), timeout_s=timeout_s)
        return UploadReply.model_validate_json(raw)

    @staticmethod
    def _mission_payload(mission: str | Path) -> tuple[str | bytes, str]:
        """A mission's bytes (from a file path, bounded) or its text, and a name for errors."""
        if isinstance(mission, Path) or ("\n" not in mission and len(mission) < 4096 and Path(mission).is_file()):
            path = Path(mission)
            try:
                if path.stat().st_size > MAX_UPLOAD_BYTES:
                    raise MissionError(f"{path.stat().st_size} bytes: too large to upload "
                                       f"(more than {MAX_UPLOAD_BYTES} bytes)", source=str(path))
                with path.open("rb") as f:  # bounded even for a pipe
                    return f.read(MAX_UPLOAD_BYTES + 1), str(path)
            except OSError as err:
                raise MissionError(f"cannot read: {err.strerror or err}", source=str(path)) from None
        return str(mission), "<upload>"

    def status(self, *, timeout_s: float = 5.0) -> dict[str, Any]:
        return json.loads(self._query(self.keys.status, timeout_s=timeout_s))

    def command(self, name: str, mission_id: str | None = None, *, timeout_s: float = 5.0) -> dict[str, Any]:
        """Send start/hold/land/abort; returns the acknowledgement (``ok``, ``seq``, ``phase``)."""
        req = CommandRequest(command=name, mission_id=mission_id)  # type: ignore[arg-type]
        return json.loads(self._query(self.keys.command, payload=req.model_dump_json(), timeout_s=timeout_s))

    def plan(self, *, timeout_s: float = 5.0) -> SwarmPlan:
        return SwarmPlan.model_validate_json(self._query(self.keys.plan_current, timeout_s=timeout_s))

    def wait(
        self,
        mission_id: str | None = None,
        *,
        phases: frozenset[str] = TERMINAL_PHASES,
        timeout_s: float | None = None,
        poll_s: float = 0.5,
        on_status: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Poll the status until the mission reaches one of ``phases``; return that status.

        Raises ``TimeoutError`` after ``timeout_s`` and :class:`GcsUnreachable` if the
        daemon stays silent (a daemon restart in between is ridden out for 30 s).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        silent_since: float | None = None
        while True:
            try:
                status = self.status()
                silent_since = None
            except GcsUnreachable:
                silent_since = silent_since or time.monotonic()
                if time.monotonic() - silent_since > 30.0:
                    raise
                status = None
            if status is not None:
                if on_status is not None:
                    on_status(status)
                if mission_id is not None and status.get("mission_id") != mission_id:
                    raise RuntimeError(f"mission {mission_id!r} is no longer current ({status.get('mission_id')!r})")
                if status.get("phase") in phases:
                    return status
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"mission did not reach {sorted(phases)} within {timeout_s:g} s")
            time.sleep(poll_s)
