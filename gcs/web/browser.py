"""A headless Chromium for the web view's screenshots, tests and benchmark (optional).

:func:`screenshot` drives the ``chromium`` binary alone (its DevTools protocol, over
aiohttp's WebSocket client), so ``columba demo --web`` needs no test package for it; :func:`selenium_driver` gives the
tests and ``benchmarks/web_view.py`` a real browser to read the page from (selenium, the
test extra, with Debian's ``chromium-driver``).  Both say why when there is no browser.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
DRIVER_NAMES = ("chromedriver", "chromium-driver")
NO_BROWSER = "no headless Chromium here (apt-get install chromium chromium-driver)"


class NoBrowser(RuntimeError):
    """No usable headless Chromium (the message says what is missing)."""


def find_chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _flags(width: int, height: int) -> list[str]:
    return ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
            f"--window-size={width},{height}", "--no-first-run", "--disable-extensions", "--mute-audio"]


def screenshot(url: str, path: Path, *, width: int = 1600, height: int = 1000, wait_s: float = 3.0,
               timeout_s: float = 60.0, nice: int = 0) -> Path:
    """A PNG of the live page at ``url`` once it has run ``wait_s`` seconds (the feed has drawn).

    Drives the Chromium binary over its DevTools protocol (a WebSocket, with aiohttp): the
    page runs in real time, as an operator's does (``chromium --screenshot`` alone runs
    it on virtual time, before the feed has arrived).  ``nice``: the browser's niceness
    (the demo's flight shares the cores with it)."""
    import asyncio

    binary = find_chromium()
    if binary is None:
        raise NoBrowser(NO_BROWSER)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="columba-chromium-") as profile:
        argv = [binary, *_flags(width, height), f"--user-data-dir={profile}", "--remote-debugging-port=0",
                "about:blank"]
        if nice and shutil.which("nice"):
            argv = ["nice", "-n", str(nice), *argv]
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            png = asyncio.run(asyncio.wait_for(_capture(Path(profile), url, wait_s), timeout_s))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    path.write_bytes(png)
    return path


async def _capture(profile: Path, url: str, wait_s: float) -> bytes:
    import asyncio
    import base64

    import aiohttp

    port_file = profile / "DevToolsActivePort"  # Chromium writes its debugging port here
    while not port_file.is_file() or not port_file.read_text().strip():
        await asyncio.sleep(0.05)
    port = int(port_file.read_text().split()[0])
    async with aiohttp.ClientSession() as http:
        while True:
            async with http.get(f"http://127.0.0.1:{port}/json/list") as res:
                pages = [t for t in await res.json(content_type=None) if t.get("type") == "page"]
            if pages:
                break
            await asyncio.sleep(0.05)
        async with http.ws_connect(pages[0]["webSocketDebuggerUrl"], max_msg_size=0) as ws:
            ids = iter(range(1, 1 << 30))

            async def call(method: str, **params: Any) -> dict[str, Any]:
                k = next(ids)
                await ws.send_json({"id": k, "method": method, "params": params})
                async for msg in ws:
                    data = msg.json()
                    if data.get("id") == k:
                        if "error" in data:
                            raise NoBrowser(f"chromium: {method}: {data['error'].get('message')}")
                        return data.get("result", {})
                raise NoBrowser("chromium closed the DevTools connection")

            await call("Page.enable")
            await call("Page.navigate", url=url)
            await asyncio.sleep(wait_s)
            shot = await call("Page.captureScreenshot", format="png")
    return base64.b64decode(shot["data"])


def selenium_driver(width: int = 1600, height: int = 1000) -> Any:
    """A headless Chromium under selenium (the caller quits it); raises :class:`NoBrowser`."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise NoBrowser("selenium is not installed (pip install '.[test]')") from None
    binary = find_chromium()
    driver_path = next((p for p in (shutil.which(n) for n in DRIVER_NAMES) if p), None)
    if binary is None or driver_path is None:
        raise NoBrowser(NO_BROWSER)
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in _flags(width, height):
        options.add_argument(flag)
    try:
        return webdriver.Chrome(options=options, service=Service(driver_path))
    except Exception as err:  # a driver that does not match the browser, no display libraries, ...
        raise NoBrowser(f"headless Chromium did not start: {str(err).splitlines()[0]}") from None
