"""Run the simulated robot: ``python -m services.sim [--config PATH]``."""

from services.common.runtime import main_entry
from services.sim.service import run

raise SystemExit(main_entry("sim", run))
