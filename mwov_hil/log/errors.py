"""The one exception type of mwov_hil.log and the log readers: a one-line, user-facing message."""


class LogError(Exception):
    """A log file that cannot be written or read; `str(e)` is one line naming the file and the cause."""
