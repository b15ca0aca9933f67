"""Run the actuation service: ``python -m services.actuation [--config PATH]``."""

from services.actuation.service import run
from services.common.runtime import main_entry

raise SystemExit(main_entry("actuation", run))
