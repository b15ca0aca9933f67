"""Screenshot of the dashboard on the live simulated stack, for the README.

Starts `auv up --sim` on free loopback ports with the robot's default configuration, lets
the robot drive toward the wall for a while, loads the dashboard in Debian's chromium
(Playwright, no browser download) and saves docs/dashboard.png. Stops everything after.

    .venv/bin/python scripts/screenshot.py [--wait 25] [--out docs/dashboard.png]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parents[1]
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--wait", type=float, default=25.0, help="seconds of driving first")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "dashboard.png")
    args = ap.parse_args()
    z, h, v = free_port(), free_port(), free_port()
    token = "screenshot-token-0123456789"
    env = {
        **os.environ,
        "AUV_CONFIG": str(ROOT / "config" / "auv0.toml"),
        "AUV_DASHBOARD__TOKEN": token,
        "AUV_DASHBOARD__HOST": "127.0.0.1",
    }
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--sim",
            "--zenoh",
            f"tcp/127.0.0.1:{z}",
            "--dashboard-port",
            str(h),
            "--viser-port",
            str(v),
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        time.sleep(args.wait)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{h}/#token={token}", timeout=60000)
            time.sleep(20)  # software WebGL draws a few frames per second
            args.out.write_bytes(page.screenshot(timeout=60000))
            browser.close()
        print(f"wrote {args.out}")
    finally:
        os.killpg(up.pid, signal.SIGINT)
        up.wait(20)


if __name__ == "__main__":
    main()
