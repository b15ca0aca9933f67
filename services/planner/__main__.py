"""Run the planner service: ``python -m services.planner [--config PATH]``."""

from services.common.runtime import main_entry
from services.planner.service import run

raise SystemExit(main_entry("planner", run))
