"""The live web view in a real headless Chromium during a loopback flight.

The page shows every vehicle where the daemon's MAVLink monitor has it (parked, in flight,
held), its safety figures are the daemon's status figures, and Hold pressed on the page
holds the swarm with the operator token and is refused without it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest

from columba.gcs.harness import LoopbackStack
from columba.gcs.web.browser import NoBrowser, selenium_driver

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[2]
COUNT = 4
SAFETY = ("min_separation_m", "conflicts", "tube_exits", "disc_exits", "obstacle_contacts")


def _mission(tmp_path: Path) -> Path:
    text = (REPO / "configs" / "sine_tube.toml").read_text()
    text = (text.replace('id = "sine-tube"', 'id = "web-view"').replace("count = 10", f"count = {COUNT}")
            .replace('hierarchy = "table1"', 'hierarchy = "auto"'))
    path = tmp_path / "web_view.toml"
    path.write_text(text)
    return path


def _wait(predicate, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} not reached within {timeout_s:g} s")


def _page(driver: Any) -> dict[str, Any]:
    # what the map drew and the frame it drew it from
    return driver.execute_script("return {frame: window.columba.drawnFrame, scene: window.columba.scene,"
                                 " rendered: window.columba.rendered};")


def _drawn(page: dict[str, Any]) -> dict[int, tuple[float, float]]:
    """Where the page drew each vehicle [m], checked against the frame it drew."""
    frame, scene = page["frame"], page["scene"]
    drawn = {r["sysid"]: (r["x"], r["y"]) for r in page["rendered"]}
    assert sorted(drawn) == list(range(1, COUNT + 1)), drawn
    for k, v in enumerate(scene["vehicles"]):
        assert drawn[v["sysid"]] == (frame["x"][k] / 100, frame["y"][k] / 100)  # the map drew the frame
    return drawn


def _monitor(status: dict[str, Any]) -> dict[int, tuple[float, float]]:
    return {v["sysid"]: tuple(v["xy"]) for v in status["vehicles"]}


def _positions_match(page: dict[str, Any], status: dict[str, Any]) -> float:
    """The largest distance between where the page drew a vehicle and where the monitor has it."""
    drawn, monitor = _drawn(page), _monitor(status)
    return max(math.dist(drawn[i], monitor[i]) for i in drawn)


def _segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ab = (b[0] - a[0], b[1] - a[1])
    t = ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / max(ab[0] ** 2 + ab[1] ** 2, 1e-12)
    t = min(max(t, 0.0), 1.0)
    return math.dist(p, (a[0] + t * ab[0], a[1] + t * ab[1]))


def _positions_match_moving(before: dict[str, Any], status: dict[str, Any], after: dict[str, Any]) -> float:
    """In flight: the monitor's position of each vehicle at the status query lies on what the
    page drew, between the frame it drew before the query and the one after (both frames
    read the monitor's tracks, the first before the status did, the second after)."""
    a, b, monitor = _drawn(before), _drawn(after), _monitor(status)
    return max(_segment_distance(monitor[i], a[i], b[i]) for i in monitor)


def test_the_page_shows_the_monitor_and_hold_needs_the_token(tmp_path: Path) -> None:
    try:
        driver = selenium_driver()
    except NoBrowser as why:
        pytest.skip(str(why))
    from selenium.webdriver.common.by import By

    stack = LoopbackStack(_mission(tmp_path), tmp_path / "stack", COUNT, web=True)
    try:
        stack.start()
        client = stack.client()
        token = stack.web_token()
        driver.get(stack.web_url)
        _wait(lambda: (_page(driver)["scene"] or {}).get("mission_id") == "web-view", 20, "the page's scene")
        assert len(driver.find_elements(By.CSS_SELECTOR, "#vehicles tbody tr")) == COUNT
        stack.wait_agents_up(client)

        # parked in the start formation: exactly where the monitor has them
        _wait(lambda: len(_page(driver)["rendered"]) == COUNT, 20, "every vehicle drawn")
        page, status = _page(driver), client.status()
        parked = _positions_match(page, status)
        assert parked <= 0.1, parked

        assert client.command("start", "web-view")["ok"]
        _wait(lambda: min(v.get("progress") or 0.0 for v in client.status()["vehicles"]) > 0.05, 60,
              "the swarm under way")
        # in flight: each vehicle where the monitor has it; the figures the status's, in order
        before = _page(driver)
        status = client.status()
        after = _wait(lambda: (lambda p: p if p["frame"]["t"] > status["gcs_time"] + 0.05 else None)(_page(driver)),
                      5, "a frame after the status")
        assert before["frame"]["phase"] == "flying"
        assert all(math.hypot(vx, vy) > 30 for vx, vy in zip(before["frame"]["vx"], before["frame"]["vy"]))
        flying = _positions_match_moving(before, status, after)
        assert flying <= 0.1, flying
        b, s, a = before["frame"]["safety"], status["monitor"], after["frame"]["safety"]
        assert b["min_separation_m"] >= s["min_separation_m"] >= a["min_separation_m"]
        for key in SAFETY[1:]:
            assert b[key] <= s[key] <= a[key], key

        # Hold without the token: refused, the swarm flies on
        driver.find_element(By.ID, "token").clear()
        driver.find_element(By.ID, "btn-hold").click()
        message = driver.find_element(By.ID, "message")
        _wait(lambda: message.get_attribute("data-kind") == "error", 10, "the refusal shown")
        assert "401" in message.text and "token" in message.text, message.text
        assert client.status()["phase"] == "flying"

        # with it: the swarm holds, and the vehicles' own telemetry shows them stop
        driver.find_element(By.ID, "token").send_keys(token)
        driver.find_element(By.ID, "btn-hold").click()
        _wait(lambda: message.get_attribute("data-kind") == "ok", 10, "hold accepted")
        assert client.status()["phase"] == "holding"
        hold_mode = None

        def stopped() -> bool:
            nonlocal hold_mode
            frame = _page(driver)["frame"]
            modes = {frame["m"][k] for k in range(COUNT)}
            hold_mode = _page(driver)["scene"]["modes"][modes.pop()] if len(modes) == 1 else None
            return hold_mode == "HOLD" and all(math.hypot(vx, vy) < 10 for vx, vy in zip(frame["vx"], frame["vy"]))

        _wait(stopped, 15, "every vehicle in HOLD and at rest (< 0.1 m/s)")
        assert driver.find_element(By.ID, "phase").get_attribute("data-phase") == "holding"
        time.sleep(0.5)
        page, status = _page(driver), client.status()
        held = _positions_match(page, status)
        assert held <= 0.1, held
        print(f"page vs monitor: parked {parked:.3f} m, flying {flying:.3f} m, held {held:.3f} m")
        for key in SAFETY:  # the figures on the page are the status's
            shown = driver.find_element(By.ID, f"s-{key}").get_attribute("data-value")
            assert float(shown) == float(status["monitor"][key]), (key, shown, status["monitor"][key])
        breaches = driver.find_element(By.ID, "s-geofence_breaches").get_attribute("data-value")
        assert int(breaches) == status["geofence"]["breaches"] == 0
        rows = driver.find_elements(By.CSS_SELECTOR, "#vehicles tbody tr")
        assert sorted(r.get_attribute("data-state") for r in rows) == ["holding"] * COUNT

        # a bad mission file uploaded from the page: the daemon's error, naming the field; the swarm holds on
        bad = tmp_path / "bad.toml"
        bad.write_text(_mission(tmp_path).read_text().replace("[swarm]", "[swarm]\ncolour = 'red'"))
        driver.find_element(By.ID, "mission-file").send_keys(str(bad))
        driver.find_element(By.ID, "btn-upload").click()
        _wait(lambda: message.get_attribute("data-kind") == "error", 20, "the upload's refusal shown")
        assert "swarm.colour" in message.text and "bad.toml" in message.text, message.text
        assert client.status()["phase"] == "holding"
        assert stack.dead() == []
    finally:
        driver.quit()
        stack.stop()
