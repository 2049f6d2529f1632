"""mpc-smg: safe and live multi-robot navigation in constrained spaces."""

__version__ = "0.1.0"
