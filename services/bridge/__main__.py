"""Run the bridge service: ``python -m services.bridge [--config PATH]``."""

from services.bridge.service import run
from services.common.runtime import main_entry

raise SystemExit(main_entry("bridge", run))
