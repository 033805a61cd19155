"""Run logging to MCAP (writer thread, crash safety, recovery) and reading logs back."""
