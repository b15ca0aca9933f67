"""End-to-end control latency of the stack, against a raw zenoh-python relay chain.

What is timed: a SENSORS frame entering the bridge (``rx_ns``, stamped when the bridge
decodes it) to the MOTORS frame derived from it leaving the bridge (``tx_ns``, after the
write), through sensing, planner and actuation: four bus hops via the router. The bridge
publishes both stamps on ``bridge/motors`` (CLOCK_MONOTONIC is shared by processes).

Peer, in the same run: a raw chain of the same four hops through a router, with plain
zenoh callbacks and no asyncio, decoding or computation: origin -> relay -> relay ->
relay -> origin, ~300-byte payloads at the same 50 Hz.

Run: ``.venv/bin/python bench/latency.py [--seconds 60]``. Prints p50, p99 and max of
both, their ratio, and CPU per service (share of one core).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.bus import Bus, BusConfig  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.messages import MotorsSent  # noqa: E402

SERVICES = ("sim", "bridge", "sensing", "planner", "actuation")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(endpoint: str, timeout: float = 20.0) -> None:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection((host, int(port)), 0.2).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def stats(lat_s: list[float]) -> dict[str, float]:
    a = np.asarray(lat_s) * 1e3
    return {
        "n": float(len(a)),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def start(name: str, module: str, env: dict[str, str], logdir: Path) -> subprocess.Popen[bytes]:
    log = open(logdir / f"{name}.log", "wb")  # noqa: SIM115
    p = subprocess.Popen(
        [sys.executable, "-m", module],
        env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        start_new_session=True,
    )
    log.close()
    return p


def stop_all(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def bench_stack(seconds: float, logdir: Path) -> tuple[dict[str, float], dict[str, float]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    lst = json.dumps([endpoint])
    env = {
        "AUV_CONFIG": "/dev/null",
        "AUV_ROBOT__ID": "bench",
        "AUV_BUS__LISTEN": lst,
        "AUV_BUS__CONNECT": lst,
        "AUV_SIM__DEVICE__PTY_LINK": str(logdir / "ttySIM"),
        "AUV_BRIDGE__PORT": str(logdir / "ttySIM"),
        "AUV_LOGGING__LEVEL": "WARNING",
    }
    procs = [start("router", "services.router", env, logdir)]
    wait_port(endpoint)
    pids: dict[str, subprocess.Popen[bytes]] = {}
    for name in SERVICES:
        pids[name] = start(name, f"services.{name}", env, logdir)
        procs.append(pids[name])
    lat: list[float] = []
    stages: dict[str, list[float]] = {"state": [], "planner_command": [], "actuation_command": []}

    def observe(session: zenoh.Session, keys: Keys) -> list[zenoh.Subscriber]:
        """Where the time goes: when each stage's message reaches an observer, after rx_ns
        (the observer's own hop, ~a quarter of a relay hop, is included in each)."""
        subs = []
        for stage in stages:
            out = stages[stage]

            def cb(smp: zenoh.Sample, out: list[float] = out) -> None:
                now = time.monotonic_ns()
                rx = msgspec.json.decode(smp.payload.to_bytes(), type=_Trace).rx_ns
                if rx:
                    out.append((now - rx) * 1e-9)

            subs.append(session.declare_subscriber(getattr(keys, stage), cb))
        return subs

    async def collect() -> dict[str, float]:
        bus_cfg = BusConfig(connect=[endpoint], open_timeout_s=15)
        async with Bus(bus_cfg, Keys("bench"), "dashboard") as bus:
            sub = bus.subscribe(Keys("bench").motors_out, MotorsSent, maxsize=4096)
            # Warm up: wait until traced MOTORS frames flow.
            deadline = time.monotonic() + 30
            while True:
                m = await asyncio.wait_for(sub.get(), max(0.1, deadline - time.monotonic()))
                if m.ref_rx_ns:
                    break
            await asyncio.sleep(2.0)
            while sub.poll() is not None:
                pass
            cpu0 = {n: cpu_s(p.pid) for n, p in pids.items()}
            assert bus.session is not None
            observers = observe(bus.session, Keys("bench"))
            t0 = time.monotonic()
            end = t0 + seconds
            seen: set[int] = set()
            while time.monotonic() < end:
                m = await asyncio.wait_for(sub.get(), 5)
                # The first MOTORS frame derived from each SENSORS frame (later ones are
                # re-sends of the same decision, e.g. heartbeats, not new derivations).
                if m.ref_rx_ns and m.ref_rx_ns not in seen:
                    seen.add(m.ref_rx_ns)
                    lat.append((m.tx_ns - m.ref_rx_ns) * 1e-9)
            wall = time.monotonic() - t0
            for o in observers:
                o.undeclare()
            return {n: (cpu_s(p.pid) - cpu0[n]) / wall for n, p in pids.items()}

    try:
        cpu = asyncio.run(collect())
    finally:
        stop_all(procs)
    print(
        "where the time goes (after the SENSORS frame entered the bridge, as an observer "
        "sees each stage's message), p50 / p99 ms:"
    )
    for stage, values in stages.items():
        if values:
            st = stats(values)
            print(f"  {stage:20} {st['p50']:.3f} / {st['p99']:.3f}")
    return stats(lat), cpu


class _Trace(msgspec.Struct):
    rx_ns: int = 0


RELAY = r"""
import sys, time, zenoh, json
ep, kin, kout = sys.argv[1:4]
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([ep]))
c.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(c) as s:
    pub = s.declare_publisher(kout, express=True)
    sub = s.declare_subscriber(kin, lambda smp: pub.put(smp.payload.to_bytes()))
    print("ready", flush=True)
    try:
        sys.stdin.read()
    finally:
        sub.undeclare(); pub.undeclare()
"""


def bench_raw(seconds: float, logdir: Path) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {
        "AUV_CONFIG": "/dev/null",
        "AUV_BUS__LISTEN": json.dumps([endpoint]),
        "AUV_LOGGING__LEVEL": "WARNING",
    }
    router = start("raw-router", "services.router", env, logdir)
    wait_port(endpoint)
    relays = []
    for i in range(3):
        relays.append(
            subprocess.Popen(
                [sys.executable, "-c", RELAY, endpoint, f"raw/{i}", f"raw/{i + 1}"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                start_new_session=True,
            )
        )
    try:
        for r in relays:
            assert r.stdout is not None
            r.stdout.readline()
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
        lat: list[float] = []
        sent: dict[int, int] = {}
        with zenoh.open(c) as s:
            pub = s.declare_publisher("raw/0", express=True)

            def back(smp: zenoh.Sample) -> None:
                now = time.monotonic_ns()
                seq = int.from_bytes(smp.payload.to_bytes()[:4], "little")
                t = sent.pop(seq, None)
                if t is not None:
                    lat.append((now - t) * 1e-9)

            sub = s.declare_subscriber("raw/3", back)
            time.sleep(1.0)
            pad = b"x" * 296
            seq = 0
            t_next = time.monotonic()
            warm_end = t_next + 2.0
            end = warm_end + seconds
            while time.monotonic() < end:
                seq += 1
                if time.monotonic() < warm_end:
                    sent.pop(seq - 1, None)
                sent[seq] = time.monotonic_ns()
                pub.put(seq.to_bytes(4, "little") + pad)
                t_next += 0.02
                time.sleep(max(0.0, t_next - time.monotonic()))
            time.sleep(0.2)
            sub.undeclare()
            pub.undeclare()
        n_warm = int(2.0 / 0.02)
        return stats(lat[n_warm:])
    finally:
        for r in relays:
            assert r.stdin is not None
            r.stdin.close()
        for r in relays:
            try:
                r.wait(5)
            except subprocess.TimeoutExpired:
                r.kill()
        stop_all([router])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="auv-bench-") as tmp:
        logdir = Path(tmp)
        print(f"stack: 50 Hz SENSORS, {args.seconds:.0f} s ...", flush=True)
        stack, cpu = bench_stack(args.seconds, logdir)
        print(f"raw relay chain: 4 hops, 50 Hz, {args.seconds:.0f} s ...", flush=True)
        raw = bench_raw(args.seconds, logdir)
    print()
    print(f"{'':28} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for name, s in (("stack bridge->bridge", stack), ("raw zenoh chain (4 hops)", raw)):
        print(f"{name:28} {s['n']:6.0f} {s['p50']:8.3f} {s['p99']:8.3f} {s['max']:8.3f}")
    r50, r99 = stack["p50"] / raw["p50"], stack["p99"] / raw["p99"]
    print(f"ratio stack/raw: p50 {r50:.2f}x, p99 {r99:.2f}x")
    print("goal: stack p99 <= 2 ms and <= 1.5x the raw chain")
    print(
        "CPU per service (share of one core): "
        + ", ".join(f"{n} {100 * c:.1f}%" for n, c in cpu.items())
    )


if __name__ == "__main__":
    main()
