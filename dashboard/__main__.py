"""Run the dashboard: ``python -m dashboard [--config PATH]``."""

from dashboard.service import run
from services.common.runtime import main_entry

raise SystemExit(main_entry("dashboard", run))
