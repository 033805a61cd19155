"""Run logging to MCAP (writer thread, crash safety, recovery) and reading logs back.

The control loop calls `RunLogger` (writer.py) methods, which only queue tuples; offline simulations
are logged after the run by `log_sim_result` (sim_log.py). docs/logging.md describes the file.
"""

from mwov_hil.log.errors import LogError
from mwov_hil.log.sim_log import log_sim_result
from mwov_hil.log.writer import LogSummary, RunLogger, open_run_log

__all__ = ["LogError", "LogSummary", "RunLogger", "open_run_log", "log_sim_result"]
