"""The operator's live web view, served by the GCS daemon (``columba gcs serve``).

* :mod:`columba.gcs.web.feed`: what the page is sent (pure): one *scene* message per change
  of the static things (bounds, obstacles, the tube of each plan version) and a compact
  *frame* of arrays per update, built from the daemon's own MAVLink monitor; the
  per-vehicle link quality from the frames' MAVLink sequence numbers (:class:`LinkMeter`).
* :mod:`columba.gcs.web.auth`: the operator token check of the page's controls.
* :mod:`columba.gcs.web.server`: the aiohttp application in a thread of its own (its own
  asyncio loop) inside the daemon process: the page, the WebSocket feed, the controls.
* ``static/``: the page itself (vanilla JavaScript on a canvas; nothing fetched from outside).
* :mod:`columba.gcs.web.browser`: a headless Chromium for screenshots (``columba demo
  --web``), the browser tests and ``benchmarks/web_view.py``.

The web view imports nothing of the daemon: :meth:`columba.gcs.daemon.service.GcsDaemon.start_web`
hands it the daemon, whose ``live()``, ``status()``, ``command()`` and ``upload()`` it calls.
"""
