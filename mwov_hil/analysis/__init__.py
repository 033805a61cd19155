"""Post-run analysis: metrics on time series (shared by sim, HIL summary and log analysis), plots."""
