"""The service runtime: argument parsing, configuration, structured logs, clean shutdown.

Every ``services/<name>/__main__.py`` is ``raise SystemExit(main_entry("<name>", run))``
where ``run(cfg)`` is the service's async shell. SIGINT and SIGTERM cancel the shell, so
its ``async with`` blocks undeclare everything and close the session before exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

from services.common.settings import ConfigError


class _Formatter(logging.Formatter):
    """One line per event: ``time level service=<name> logger event key=value ...``."""

    def __init__(self, service: str) -> None:
        super().__init__(
            "%(asctime)s.%(msecs)03d %(levelname)s service=" + service + " %(name)s %(message)s",
            "%H:%M:%S",
        )


def setup_logging(service: str, level: str = "INFO") -> None:
    """Configure the root logger for one service process (stderr, one line per event)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


def fields(**kw: Any) -> str:
    """Render ``key=value`` pairs for a structured log line."""
    return " ".join(f"{k}={v}" for k, v in kw.items())


def base_parser(service: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}")
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="robot configuration TOML (default: $AUV_CONFIG or config/auv0.toml)",
    )
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING, ...")
    return parser


async def run_cancellable(coro: Awaitable[None]) -> None:
    """Await ``coro``; SIGINT or SIGTERM cancels it (so its cleanup runs) and returns."""
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(coro)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    try:
        await task
    except asyncio.CancelledError:
        if not task.cancelled():
            raise


def main_entry(
    service: str,
    run: Callable[..., Awaitable[None]],
    argv: Sequence[str] | None = None,
    parser: argparse.ArgumentParser | None = None,
) -> int:
    """Parse arguments, load configuration, run the service until SIGINT/SIGTERM.

    ``run`` is called as ``run(cfg)`` or, when a custom parser is given, ``run(cfg, args)``.
    """
    from services.config import load_config  # late: keeps `--help` fast

    parser = parser or base_parser(service)
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"{service}: configuration error: {exc}", file=sys.stderr)
        return 2
    setup_logging(service, args.log_level or cfg.logging.level)
    log = logging.getLogger(f"services.{service}")
    # The effective configuration, once: what differs from the defaults at INFO (short
    # enough to read in `auv up`'s merged output), all of it at DEBUG.
    source = args.config or os.environ.get("AUV_CONFIG", "config/auv0.toml (if present)")
    changed = cfg.model_dump(mode="json", exclude_defaults=True)
    log.info("config source=%s non_default=%s", source, json.dumps(changed, separators=(",", ":")))
    log.debug("config full=%s", json.dumps(cfg.model_dump(mode="json"), separators=(",", ":")))
    log.info("start pid=%d", os.getpid())
    try:
        if parser is not None and run.__code__.co_argcount >= 2:
            asyncio.run(run_cancellable(run(cfg, args)))
        else:
            asyncio.run(run_cancellable(run(cfg)))
    except KeyboardInterrupt:
        pass
    except Exception:
        log.exception("crash")
        return 1
    log.info("stop")
    return 0
