import os
import tempfile

os.environ.setdefault("RERUN_ANALYTICS", "0")
# Runs the tests start (sim, run) log to MCAP by default; keep them out of the checkout's logs/.
os.environ.setdefault("MWOV_HIL_LOG_DIR", tempfile.mkdtemp(prefix="mwov-hil-test-logs-"))
