"""mwov-hil: HIL CAN bridge, controllers and logger for a four-Mecanum-wheel vehicle."""

__version__ = "0.1.0"
