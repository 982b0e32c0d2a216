"""The web view's HTTP and WebSocket server: aiohttp in a thread (and asyncio loop) of its own.

``WebServer(daemon, host=..., port=..., auth=...)`` serves, inside the daemon process:

* ``GET /``: the page (``static/index.html``, ``app.js``, ``style.css``: shipped in the
  package, nothing fetched from outside);
* ``GET /ws``: the live feed (:mod:`columba.gcs.web.feed`): the scene on connect and on
  every change, then a frame at ``rate_hz``.  A viewer whose previous frame is still being
  sent skips this one (a slow browser never backs the feed up);
* ``GET /api/status``: the daemon's status reply, as ``columba mission status --json``;
* ``GET /api/scene``, ``GET /api/frame``: the latest messages (for scripts and tests);
* ``POST /api/command`` (JSON ``{"command": "start" | "hold" | "land" | "abort"}``) and
  ``POST /api/upload`` (the mission TOML as the body; ``?name=FILE&start=1``): the
  controls, only with the operator token (:mod:`columba.gcs.web.auth`; 401 without one,
  403 with a wrong one, and nothing happens to the swarm).  They call the daemon's own
  in-process ``command()`` and ``upload()`` (on a worker thread: planning takes seconds),
  so the page gets exactly the reply the CLI gets: an invalid mission's error names the
  file and the field (HTTP 422), a refused command says why (409).

Viewing needs no token.  The daemon object needs ``live()``, ``status()``, ``command()``,
``upload()`` and ``config.upload`` (:class:`~columba.planner.mission.schema.UploadLimits`);
``store`` is used, when present, for the tubes of older plan versions.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from columba.gcs.web.auth import OperatorAuth
from columba.gcs.web.feed import Feed, LinkMeter, dumps

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
IDLE_RATE_HZ = 2.0  # without viewers the feed still samples the min-separation plot
COMMANDS = ("start", "hold", "land", "abort")
SECURITY_HEADERS = {
    "Content-Security-Policy": ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
                                "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


class WebServer:
    """The live view of ``daemon`` on ``http://host:port/`` (``port = 0``: a free one)."""

    def __init__(self, daemon: Any, *, host: str = "127.0.0.1", port: int = 8080, auth: OperatorAuth,
                 rate_hz: float = 10.0, link: LinkMeter | None = None) -> None:
        self.daemon = daemon
        self.host = host
        self.requested_port = port
        self.auth = auth
        self.rate_hz = float(rate_hz)
        self.feed = Feed(daemon, link)
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._clients: dict[web.WebSocketResponse, asyncio.Task | None] = {}
        self._stop: asyncio.Event | None = None
        self._last_frame: str | None = None
        self.frames_built = 0
        self.build_s = 0.0  # time spent building frames [s], for the benchmark

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}/"

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 10.0) -> None:
        """Listen (raises OSError if the port is taken) and serve on a thread of its own."""
        started = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            loop = self._loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._serve(started))
            except BaseException as err:  # reported to start(), or logged once serving
                if not started.is_set():
                    failure.append(err)
                    started.set()
                else:
                    log.exception("web view stopped")
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="gcs-web", daemon=True)
        self._thread.start()
        if not started.wait(timeout_s):
            raise RuntimeError(f"web view did not start within {timeout_s:g} s")
        if failure:
            self._thread.join(timeout=2.0)
            self._thread = None
            raise failure[0]
        log.info("web view on %s", self.url)

    def stop(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:  # the loop closed meanwhile
                pass
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None

    async def _serve(self, started: threading.Event) -> None:
        self._stop = asyncio.Event()
        max_bytes = getattr(getattr(getattr(self.daemon, "config", None), "upload", None), "max_bytes", 1 << 20)
        app = web.Application(client_max_size=max_bytes + 1, middlewares=[_headers])
        app.add_routes([
            web.get("/", self._index),
            web.get("/ws", self._ws),
            web.get("/api/status", self._status),
            web.get("/api/scene", self._scene),
            web.get("/api/frame", self._frame),
            web.post("/api/command", self._command),
            web.post("/api/upload", self._upload),
            web.static("/static", STATIC_DIR),
        ])
        self._runner = web.AppRunner(app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.requested_port)
        try:
            await site.start()
        except BaseException:
            await self._runner.cleanup()
            raise
        self.port = int(self._runner.addresses[0][1])
        started.set()
        feeder = asyncio.ensure_future(self._feed_loop())
        try:
            await self._stop.wait()
        finally:
            feeder.cancel()
            for ws in list(self._clients):
                await ws.close()
            await self._runner.cleanup()

    # ------------------------------------------------------------------ the feed
    async def _feed_loop(self) -> None:
        next_t = time.monotonic()
        while True:
            period = 1.0 / (self.rate_hz if self._clients else IDLE_RATE_HZ)
            try:
                self._update()
            except Exception:  # a view must never take the daemon down
                log.exception("web feed update failed")
            next_t = max(next_t + period, time.monotonic())
            await asyncio.sleep(next_t - time.monotonic())

    def _update(self) -> None:
        t0 = time.perf_counter()
        scene, frame = self.feed.update()
        self.build_s += time.perf_counter() - t0
        self.frames_built += 1
        self._last_frame = frame
        for ws, pending in list(self._clients.items()):
            if ws.closed:
                continue
            if scene is not None:  # never skipped: the frames after it depend on it
                asyncio.ensure_future(ws.send_str(scene))
            if pending is None or pending.done():
                self._clients[ws] = asyncio.ensure_future(ws.send_str(frame))

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        try:
            self._update()  # the newest scene for the newcomer (others get it only if it changed)
        except Exception:
            log.exception("web feed update failed")
        await ws.send_str(dumps(self.feed.scene))
        self._clients[ws] = None
        try:
            async for msg in ws:  # viewers only listen; anything they send is ignored
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.pop(ws, None)
        return ws

    # ------------------------------------------------------------------ viewing
    async def _index(self, _request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    async def _status(self, _request: web.Request) -> web.Response:
        status = await asyncio.get_running_loop().run_in_executor(None, self.daemon.status)
        return web.json_response(status, dumps=lambda o: json.dumps(o, default=str))

    async def _scene(self, _request: web.Request) -> web.Response:
        return web.Response(text=dumps(self.feed.scene), content_type="application/json")

    async def _frame(self, _request: web.Request) -> web.Response:
        return web.Response(text=self._last_frame or "null", content_type="application/json")

    # ------------------------------------------------------------------ controls
    def _refused(self, request: web.Request) -> web.Response | None:
        refusal = self.auth.check(request.headers)
        if refusal is None:
            return None
        log.warning("web view: %s %s refused from %s: %s", request.method, request.path, request.remote,
                    refusal.message)
        return web.json_response({"ok": False, "error": refusal.message}, status=refusal.status)

    async def _command(self, request: web.Request) -> web.Response:
        refused = self._refused(request)
        if refused is not None:
            return refused
        try:
            body = await request.json()
            name = body["command"]
            mission_id = body.get("mission_id")
            if name not in COMMANDS:
                raise ValueError
        except (ValueError, KeyError, TypeError, AttributeError):
            return web.json_response({"ok": False, "error": f"command: must be one of {', '.join(COMMANDS)}"},
                                     status=400)
        log.info("web view: command %s from %s", name, request.remote)
        ack = await asyncio.get_running_loop().run_in_executor(None, self.daemon.command, name, mission_id)
        return web.json_response(ack, status=200 if ack.get("ok") else 409)

    async def _upload(self, request: web.Request) -> web.Response:
        refused = self._refused(request)
        if refused is not None:
            return refused
        from columba.planner.mission.schema import DEFAULT_LIMITS, MissionError, decode_mission_bytes

        name = (request.query.get("name") or "<web upload>")[:256]
        start = request.query.get("start", "") in ("1", "true", "yes")
        try:
            payload = await request.read()
        except web.HTTPRequestEntityTooLarge as err:
            return web.json_response({"ok": False, "error": f"{name}: {err.text}", "field": None}, status=413)
        limits = getattr(getattr(self.daemon, "config", None), "upload", None) or DEFAULT_LIMITS
        try:  # size and encoding before anything reads the text, as the Zenoh upload does
            text = decode_mission_bytes(payload, name, limits)
        except MissionError as err:
            return web.json_response({"ok": False, "error": str(err), "field": err.field or None}, status=422)
        log.info("web view: upload %s (%d bytes) from %s", name, len(payload), request.remote)
        loop = asyncio.get_running_loop()
        reply = await loop.run_in_executor(None, lambda: self.daemon.upload(text, start=start, source=name))
        body = reply.model_dump(mode="json") if hasattr(reply, "model_dump") else dict(reply)
        return web.json_response(body, status=200 if body.get("ok") else 422)


@web.middleware
async def _headers(request: web.Request, handler: Any) -> web.StreamResponse:
    response = await handler(request)
    if response.prepared:  # a WebSocket, already answered
        return response
    for key, value in SECURITY_HEADERS.items():
        response.headers.setdefault(key, value)
    return response
