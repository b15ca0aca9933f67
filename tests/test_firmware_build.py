"""The firmware builds with the Debian AVR toolchain and fits the ATmega328P with room left.

Skip rule: without avr-gcc (or the Arduino core) a non-root run skips loudly; as root the
tools must be there (scripts/setup.sh installs them), so their absence fails.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino")
FLASH_BYTES = 32 * 1024
RAM_BYTES = 2 * 1024
LIMIT = 0.60


def require_avr_toolchain() -> None:
    """Skip (not root) or fail (root) when the AVR toolchain or Arduino core is missing."""
    missing = [
        t
        for t in ("avr-gcc", "avr-g++", "avr-size", "avr-objcopy", "make")
        if shutil.which(t) is None
    ]
    if not CORE.is_dir():
        missing.append(str(CORE))
    if not missing:
        return
    msg = f"firmware toolchain missing: {', '.join(missing)} (scripts/setup.sh installs it)"
    if os.geteuid() == 0:
        pytest.fail(msg)
    pytest.skip("!!! SKIPPED, NOT ROOT: " + msg)


def build(build_dir: str, *options: str) -> tuple[int, int]:
    """Build the firmware into firmware/<build_dir>; return (flash bytes, RAM bytes)."""
    res = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), f"BUILD={build_dir}", *options, "firmware"],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert res.returncode == 0, f"make failed:\n{res.stdout}\n{res.stderr}"
    assert (FIRMWARE / build_dir / "auv_slave.hex").stat().st_size > 0
    prog = re.search(r"Program:\s+(\d+) bytes", res.stdout)
    data = re.search(r"Data:\s+(\d+) bytes", res.stdout)
    assert prog and data, f"avr-size output not understood:\n{res.stdout}"
    return int(prog.group(1)), int(data.group(1))


@pytest.mark.parametrize(
    ("build_dir", "options"),
    [("build", ()), ("build/ms5837", ("PRESSURE=ms5837",))],
    ids=["analog-pressure-default", "ms5837-pressure"],
)
def test_firmware_fits_the_chip(build_dir: str, options: tuple[str, ...]) -> None:
    require_avr_toolchain()
    flash, ram = build(build_dir, *options)
    print(
        f"\nfirmware {options or '(default)'}: flash {flash} B = {flash / FLASH_BYTES:.1%} "
        f"of 32 KiB, RAM {ram} B = {ram / RAM_BYTES:.1%} of 2 KiB"
    )
    assert 2000 < flash < LIMIT * FLASH_BYTES
    assert 100 < ram < LIMIT * RAM_BYTES


def test_bad_build_option_is_refused() -> None:
    require_avr_toolchain()
    res = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), "BUILD=build/bad", "PRESSURE=bmp280", "firmware"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode != 0
    assert "PRESSURE must be analog or ms5837, not 'bmp280'" in res.stderr
