"""Run the sensing service: ``python -m services.sensing [--config PATH]``."""

from services.common.runtime import main_entry
from services.sensing.service import run

raise SystemExit(main_entry("sensing", run))
