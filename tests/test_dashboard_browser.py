"""The dashboard in a real browser: Debian's chromium driven by Playwright.

A router and a dashboard run as processes; a feeder thread joins the bus, publishes a
plausible robot (state, prediction, commands, ground truth) at 20 Hz and records what the
page makes the dashboard publish. The test loads the page, waits for the 3D view to draw
(software WebGL: ~3 fps, so it waits generously), drives teleop with the keyboard, presses
the e-stop button, and saves a screenshot to docs/dashboard.png.
"""

from __future__ import annotations

import asyncio
import io
import math
import os
import secrets
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.common.bus import CONTROL, Bus, BusConfig
from services.common.keys import Keys
from services.common.messages import (
    ActuationCommand,
    BridgeStatus,
    EstimatedState,
    EstopRequest,
    EstopState,
    PlannerCommand,
    Prediction,
    SimTruth,
    TeleopCommand,
)
from tests.conftest import ROOT, Procs
from tests.test_dashboard_api import start_dashboard, start_router

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class Feeder(threading.Thread):
    """Publishes a robot circling in the pool and records teleop / e-stop requests."""

    def __init__(self, endpoint: str, keys: Keys) -> None:
        super().__init__(name="feeder", daemon=True)
        self.cfg = BusConfig(connect=[endpoint], open_timeout_s=5)
        self.keys = keys
        self.teleop: list[TeleopCommand] = []
        self.estop: list[EstopRequest] = []
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._halt = threading.Event()

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:
            self.error = exc
            self.ready.set()

    def stop(self) -> None:
        self._halt.set()
        self.join(15)

    async def _main(self) -> None:
        k = self.keys
        async with Bus(self.cfg, k, "sim") as bus:
            teleop = bus.subscribe(k.teleop, TeleopCommand)
            estop = bus.subscribe(k.estop_request, EstopRequest)
            pubs = {
                n: bus.publisher(key)
                for n, key in (
                    ("state", k.state),
                    ("pred", k.prediction),
                    ("plan", k.planner_command),
                    ("act", k.actuation_command),
                    ("truth", k.sim_truth),
                )
            }
            est_pub = bus.publisher(k.estop, CONTROL)
            bridge_pub = bus.publisher(k.bridge_status)
            await asyncio.sleep(0.3)
            self.ready.set()
            i = 0
            while not self._halt.is_set():
                i += 1
                t = i * 0.05
                yaw = 0.25 * t
                x, y = -3.0 + 0.8 * math.sin(yaw), -0.8 * math.cos(yaw)  # left of the wall
                front = 1.0 + 0.8 * math.sin(t)
                pubs["state"].put(
                    EstimatedState(
                        seq=i,
                        t_ms=i * 50,
                        t_s=t,
                        ranges_m=[front, None, 2.2, 0.6, 0.45, None],
                        depth_m=0.4,
                        attitude_rad=[0.0, 0.05, yaw],
                        rates_rad_s=[0.0, 0.0, 0.25],
                        ang_accel_rad_s2=[0.0] * 3,
                        surge_m_s=0.2,
                        motor_speed_rad_s=[15.0, 2.0, 0.0],
                        obstacles_body_m=[
                            [front + 0.25, 0.0, 0.0],
                            [0.0, -0.68, 0.0],
                            [0.0, 0.0, -0.53],
                        ],
                    )
                )
                q = [0.04, 0.55, 0.2, 0.05, 0.1, 0.03, 0.03]
                pubs["pred"].put(
                    Prediction(
                        seq=i, t_ms=i * 50, q=q, most="F", second="B", nominal="F", mode="auto"
                    )
                )
                plan = 20.0 * math.sin(0.5 * t)
                pubs["plan"].put(
                    PlannerCommand(seq=i, t_ms=i * 50, thrust=plan, steer=-5.0, ballast=1.0)
                )
                pubs["act"].put(
                    ActuationCommand(
                        seq=i,
                        t_ms=i * 50,
                        thrust=0.9 * plan,
                        steer=-5.0,
                        ballast=1.0,
                        pwm=[100, -20, 5],
                        source="auto",
                    )
                )
                pubs["truth"].put(
                    SimTruth(
                        t_s=t,
                        position_m=[x, y, -0.4],
                        attitude_rad=[0.0, 0.05, yaw],
                        velocity_m_s=[0.2, 0.0, 0.0],
                        depth_m=0.4,
                        contact=False,
                    )
                )
                if i % 10 == 0:
                    est_pub.put(EstopState(engaged=False))
                    bridge_pub.put(
                        BridgeStatus(
                            connected=True,
                            port="/dev/ttyUSB0",
                            firmware="auv-fw 1.0",
                            frames_rx=20 * i,
                            frames_tx=20 * i - 3,
                            bad_frames=1,
                        )
                    )
                while (m := teleop.poll()) is not None:
                    self.teleop.append(m)
                while (e := estop.poll()) is not None:
                    self.estop.append(e)
                await asyncio.sleep(0.05)


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def browser_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str, Feeder]]:
    if not Path(CHROMIUM).exists():
        if os.geteuid() == 0:  # scripts/setup.sh installs it as root: its absence is a bug
            pytest.fail("Debian's chromium is not installed: run scripts/setup.sh")
        pytest.skip(
            "!!! SKIPPED, NOT ROOT: Debian's chromium is not installed and "
            "scripts/setup.sh cannot install it without root"
        )
    procs = Procs(tmp_path_factory.mktemp("dashboard-browser"))
    feeder: Feeder | None = None
    try:
        endpoint = start_router(procs)
        robot = "web" + secrets.token_hex(3)
        _, base, _, token = start_dashboard(procs, endpoint, robot)
        feeder = Feeder(endpoint, Keys(robot))
        feeder.start()
        assert feeder.ready.wait(10) and feeder.error is None, feeder.error
        yield base, token, feeder
    finally:
        try:
            if feeder is not None:
                feeder.stop()
        finally:
            procs.close()  # whatever the feeder did, no process outlives the module


def _not_blank(png: bytes) -> tuple[bool, float, int]:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    std = float(img.reshape(-1, 3).std(axis=0).mean())
    colours = len(np.unique((img[::4, ::4] // 16).reshape(-1, 3), axis=0))
    return std > 12.0 and colours > 20, std, colours


def test_page_renders_teleop_and_estop_reach_the_bus(
    browser_stack: tuple[str, str, Feeder], tmp_path: Path
) -> None:
    from playwright.sync_api import sync_playwright

    base, token, feeder = browser_stack
    with sync_playwright() as pw:
        # Playwright gives the browser a fresh temporary profile itself.
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            console: list[str] = []
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
            page.goto(f"{base}/#token={token}")
            # The token moved from the fragment into storage and out of the address bar.
            assert "token" not in page.url
            page.wait_for_function(
                "document.getElementById('conn').textContent === 'live'", timeout=15000
            )
            page.wait_for_function(
                "document.getElementById('most').textContent.includes('most likely F')",
                timeout=15000,
            )
            width = page.eval_on_selector("#bar-F .fill", "e => e.style.width")
            assert width == "55%"  # q_F = 0.55
            page.wait_for_function(
                "document.getElementById('svc-sim').firstChild.className.includes('on')",
                timeout=10000,
            )
            page.wait_for_function(
                "document.getElementById('bridge').textContent.includes('auv-fw 1.0')",
                timeout=10000,
            )

            # 3D: the viser page inside the iframe draws the scene (software GL, slow).
            frame_el = page.locator("#viser")
            shots: list[tuple[float, int]] = []

            def drawn() -> bool:
                # A clip of the page, not an element shot: that waits for layout to be
                # "stable" over animation frames, which software GL makes very slow.
                box = frame_el.bounding_box()
                assert box is not None
                ok, std, colours = _not_blank(page.screenshot(clip=box, timeout=60000))
                shots.append((std, colours))
                return ok

            wait_for(drawn, 60, f"the 3D view to draw (std, colours so far: {shots[-3:]})")
            time.sleep(4)  # a few more software frames: cones, trail, pool
            shot = page.screenshot(timeout=60000)
            assert _not_blank(shot)[0]
            out = tmp_path / "dashboard.png"
            out.write_bytes(shot)
            if os.environ.get("AUV_UPDATE_SCREENSHOT"):  # keep CI's tree clean
                shutil.copyfile(out, ROOT / "docs" / "dashboard.png")

            # Software WebGL starves the whole page here: a 10 x 100 ms setInterval took
            # 16-21 s with the viser frame drawing, 1.0 s without (GPU browsers do not do
            # this). The input checks below need the page's timers, so the 3D frame is
            # unloaded for them.
            page.evaluate("document.getElementById('viser').src = 'about:blank'")

            # Teleop: keyboard W drives forward while held and the page has focus.
            page.locator("header .title").click()
            n0 = len(feeder.teleop)
            page.keyboard.down("w")
            got = wait_for(
                lambda: [m for m in feeder.teleop[n0:] if m.thrust > 0 and not m.release],
                10,
                "a TeleopCommand with thrust > 0",
            )
            page.keyboard.up("w")
            first = got[0]
            assert first.thrust == pytest.approx(15.0)  # 50 % of teleop_max_rad_s = 30 rad/s
            assert first.steer == 0.0 and first.ttl_ms == 500 and first.client.startswith("tab-")
            page.wait_for_function(
                "document.getElementById('teleop-state').textContent.includes('(you)')",
                timeout=10000,
            )
            # Losing focus stops sending and releases the lease.
            page.evaluate(
                "document.hasFocus = () => false; window.dispatchEvent(new Event('blur'))"
            )
            wait_for(
                lambda: [m for m in feeder.teleop[n0:] if m.release],
                10,
                "the release after the page lost focus",
            )
            n1 = len(feeder.teleop)
            time.sleep(0.6)
            assert [m for m in feeder.teleop[n1:] if not m.release] == []
            page.evaluate("delete document.hasFocus")

            # Gamepad: headless chromium has none, so one is plugged in the way the page
            # reads it (the gamepadconnected event and navigator.getGamepads): the left
            # stick forward drives thrust, a stick inside the dead zone (0.12) sends
            # nothing, and unplugging the pad releases the lease.
            page.locator("header .title").click()
            n2 = len(feeder.teleop)
            page.evaluate(
                """() => {
                  window.__pad = { index: 0, id: 'test pad', connected: true,
                                   axes: [0.05, -0.8, 0.0, 0.0], buttons: [] };
                  navigator.getGamepads = () => [window.__pad];
                  const ev = new Event('gamepadconnected');
                  Object.defineProperty(ev, 'gamepad', { value: window.__pad });
                  window.dispatchEvent(ev);
                }"""
            )
            page.wait_for_function(
                "document.getElementById('pad').textContent === 'gamepad: test pad'",
                timeout=10000,
            )
            got = wait_for(
                lambda: [m for m in feeder.teleop[n2:] if m.thrust > 0 and not m.release],
                10,
                "a TeleopCommand with thrust > 0 from the gamepad",
            )
            # stick at 0.8 of full: 0.8 x 50 % of 30 rad/s; the steer axis sits in the dead zone
            assert got[0].thrust == pytest.approx(12.0) and got[0].steer == 0.0
            page.evaluate(
                """() => {
                  const ev = new Event('gamepaddisconnected');
                  Object.defineProperty(ev, 'gamepad', { value: window.__pad });
                  window.dispatchEvent(ev);
                }"""
            )
            wait_for(
                lambda: [m for m in feeder.teleop[n2:] if m.release],
                10,
                "the release after the gamepad was unplugged",
            )
            page.wait_for_function(
                "document.getElementById('pad').textContent === 'no gamepad'", timeout=10000
            )
            n3 = len(feeder.teleop)
            time.sleep(0.6)
            assert [m for m in feeder.teleop[n3:] if not m.release] == []

            # E-stop button.
            page.locator("#estop").click()
            req = wait_for(
                lambda: [e for e in feeder.estop if e.engage], 10, "an EstopRequest(engage=True)"
            )
            assert req[0].source == "dashboard"

            page.wait_for_function(
                "document.getElementById('msg').textContent === 'e-stop requested'", timeout=10000
            )
            # A dropped telemetry connection comes back by itself, and frames flow again.
            page.evaluate("window.__frames = 0; window.__ws0 = ws; ws.close()")
            page.wait_for_function(
                "ws !== window.__ws0 && document.getElementById('conn').textContent === 'live'",
                timeout=15000,
            )
            page.evaluate("ws.addEventListener('message', () => { window.__frames += 1; })")
            page.wait_for_function("window.__frames >= 5", timeout=15000)
            errors = [c for c in console if c.startswith(("error", "pageerror"))]
            assert errors == [], errors
        finally:
            browser.close()
