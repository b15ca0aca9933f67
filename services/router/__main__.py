"""Run the Zenoh router: ``python -m services.router [--config PATH]``."""

from services.common.runtime import main_entry
from services.router.service import run

raise SystemExit(main_entry("router", run))
