"""Command-line interface: `mwov-hil <command>`; each command lives in its own module."""
