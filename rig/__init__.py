"""The OCT force rig: configuration, bus, sessions, safety, display, service wiring and the CLI."""

__version__ = "0.1.0"
