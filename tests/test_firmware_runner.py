"""The firmware-in-the-loop runner (services/sim/hil_runner.py): its pure core against the
simulated device's own models, and its asyncio shell against the real firmware in simavr.

- :func:`pwm_to_speed` is the simulated device's PWM mapping, for any words and settings;
- :class:`HilVehicle` steps the same plant as the simulated device for the same words,
  draws its sonar readings with the SensorModel's noise and lost-echo rate, and its IMU
  values turn into exactly the SensorModel's registers through the harness conversions;
- :func:`serve_hil` replaces a stale link with the harness's pty, the firmware answers on
  it, a MOTORS frame moves the vehicle, and on stop the link is gone and the harness dead.
"""

from __future__ import annotations

import asyncio
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bridge import protocol as proto
from services.common.messages import SimTruth
from services.sim.config import DeviceConfig, SensorConfig, SimConfig
from services.sim.device import SimulatedArduino
from services.sim.hil import FirmwareInTheLoop, HilSettings, accel_to_lsb, gyro_to_lsb
from services.sim.hil_runner import HilVehicle, pwm_to_speed, serve_hil
from services.sim.physics import State
from services.sim.sensors import SensorModel
from tests.test_firmware_hil import require_simulator

words = st.integers(-400, 400)


@settings(max_examples=300, deadline=None)
@given(
    pwm=st.tuples(words, words, words),
    full=st.floats(1.0, 100.0),
    band=st.integers(0, 100),
    signs=st.tuples(*[st.sampled_from((1, -1))] * 3),
)
def test_pwm_to_speed_is_the_simulated_device_mapping(
    pwm: tuple[int, int, int], full: float, band: int, signs: tuple[int, int, int]
) -> None:
    cfg = SimConfig(
        device=DeviceConfig(pwm_full_speed_rad_s=full, pwm_dead_band=band, motor_sign=signs)
    )
    dev = SimulatedArduino(cfg, world=None)
    a, b, c = (min(max(w, -255), 255) for w in pwm)
    dev.feed(proto.encode(proto.Motors(1, 0, (a, b, c))), 0.0)
    got = pwm_to_speed(pwm, cfg.device)
    for g, want in zip(got, dev.motor_cmd, strict=True):
        assert g == pytest.approx(want, abs=1e-12)
        assert abs(g) <= full + 1e-9


def test_vehicle_steps_the_simulated_device_plant() -> None:
    """Same world, same words, 0.25 s (under the device's 300 ms watchdog): same state."""
    cfg = SimConfig()
    dev = SimulatedArduino(cfg)
    veh = HilVehicle(cfg, dev.world)
    pwm = (200, -120, 60)
    dev.feed(proto.encode(proto.Motors(1, 0, pwm)), 0.0)
    for k in range(1, 26):
        dev.advance(k * 0.01)
        veh.advance(k * 0.01, pwm)
    a, b = dev.state, veh.state
    for name in ("x", "y", "z", "yaw", "u", "r", "piston"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), abs=1e-12), name
    assert b.speed == pytest.approx(a.speed, abs=1e-12)
    assert b.x > veh.world.start[0] + 1e-4  # it moved forward
    assert veh.take_truth().motors_rad_s == pytest.approx(list(dev.motor_cmd))


def test_vehicle_pins_follow_the_sensor_model() -> None:
    cfg = SimConfig(seed=3)
    veh = HilVehicle(cfg)
    model = SensorModel(cfg.sensors, cfg.plant, veh.world)
    true = model.true_ranges(veh.state)
    n = 2000
    samples = [veh.pins() for _ in range(n)]
    sc = cfg.sensors
    for k in range(6):
        got = [p.sonar_m[k] for p in samples]
        if not true[k] < sc.sonar_max_range_m:
            assert all(g is None for g in got)
            continue
        lost = sum(g is None for g in got) / n
        assert lost == pytest.approx(sc.sonar_lost_echo_prob, abs=0.01), f"sonar {k} lost rate"
        vals = [g for g in got if g is not None]
        sigma = sc.sonar_noise_m + sc.sonar_noise_rel * true[k]
        assert statistics.fmean(vals) == pytest.approx(true[k], abs=4 * sigma / math.sqrt(n))
        assert statistics.stdev(vals) == pytest.approx(sigma, rel=0.1, abs=1e-3)
    # IMU: the harness conversions give back the SensorModel's registers exactly
    quiet = SimConfig(sensors=SensorConfig(accel_noise_m_s2=0.01, gyro_noise_rad_s=0.01))
    v1, v2 = HilVehicle(quiet), HilVehicle(quiet)
    v1.state = v2.state = State(p=0.3, q=-0.2, r=0.1, roll=0.2, pitch=-0.1)
    p = v1.pins()
    model2 = SensorModel(quiet.sensors, quiet.plant, v2.world)
    rng = np.random.default_rng(quiet.seed)
    for t in model2.true_ranges(v2.state):  # the same draws as pins() before the IMU
        model2._ping(t, rng)
    accel, gyro = model2.imu(v2.state, rng)
    assert tuple(accel_to_lsb(a) for a in p.accel_m_s2) == accel
    assert tuple(gyro_to_lsb(w) for w in p.gyro_rad_s) == gyro
    assert p.motor_speed_rad_s == v1.state.speed


def test_serve_hil_links_the_firmware_and_cleans_up(tmp_path: Path) -> None:
    require_simulator()
    link = tmp_path / "ttySIM"
    link.symlink_to("/dev/nonexistent-stale-pty")  # left by a crashed run
    fil = FirmwareInTheLoop(HilSettings())
    truths: list[SimTruth] = []
    cfg = SimConfig()

    async def main() -> dict[str, float]:
        stop = asyncio.Event()
        ready: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        server = asyncio.create_task(
            serve_hil(
                cfg,
                link=link,
                hil=fil,
                on_ready=ready.set_result,
                on_truth=truths.append,
                stop=stop,
            )
        )
        port = await asyncio.wait_for(ready, 60)
        assert os.readlink(link) == port  # the stale link was replaced
        out = await asyncio.to_thread(drive, str(link))
        stop.set()
        await asyncio.wait_for(server, 10)
        return out

    def drive(path: str) -> dict[str, float]:
        """Open the link like the bridge: HELLO, then MOTORS at 20 Hz for 2 s."""
        ser = serial.Serial(path, 115200, timeout=0.01)
        dec = proto.Decoder()
        try:
            t_open = time.monotonic()
            hello = None
            while hello is None and time.monotonic() - t_open < 3.0:
                for f in dec.feed(ser.read(256)):
                    if isinstance(f, proto.Hello):
                        hello = f
            assert hello is not None and hello.name == "auv-slave"
            t_hello = time.monotonic() - t_open
            x0 = truths[-1].position_m[0]
            n0, _, _ = fil.motors_changed()
            t0 = time.monotonic()
            ser.write(proto.encode(proto.Motors(1, 0, (255, 0, 0))))
            assert fil.wait_motors(n0, 1.0) == (255, 0, 0)
            t_pins = time.monotonic() - t0
            for seq in range(2, 40):
                time.sleep(0.05)
                ser.write(proto.encode(proto.Motors(seq, 0, (255, 0, 0))))
                dec.feed(ser.read(4096))
            return {"hello_s": t_hello, "pins_s": t_pins, "dx": truths[-1].position_m[0] - x0}
        finally:
            ser.close()

    out = asyncio.run(main())
    print(
        f"\nHELLO {out['hello_s'] * 1e3:.0f} ms after open; MOTORS -> pins "
        f"{out['pins_s'] * 1e3:.1f} ms; full thrust moved {out['dx']:.3f} m in 2 s"
    )
    assert out["dx"] > 0.1
    full = pwm_to_speed((255, 0, 0), cfg.device)
    assert any(t.motors_rad_s == pytest.approx(list(full)) for t in truths)
    assert not link.exists() and not link.is_symlink(), "link left behind"
    assert not fil.running, "harness still running after stop"
